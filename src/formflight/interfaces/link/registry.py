"""The autopilot dialects by name: a new autopilot is one module
(:mod:`formflight.interfaces.link.dialect` says what it provides) and one line here."""

from __future__ import annotations

from ...errors import UserError
from . import ardupilot, px4
from .dialect import Dialect

#: every dialect the station speaks, by its ``--autopilot`` name
DIALECTS: dict[str, Dialect] = {
    px4.DIALECT.name: px4.DIALECT,
    ardupilot.DIALECT.name: ardupilot.DIALECT,
}


def get_dialect(name: str | Dialect) -> Dialect:
    """The dialect called ``name`` (a :class:`Dialect` is returned as it is).

    Raises:
        UserError: naming the bad value and the allowed names.
    """
    if isinstance(name, Dialect):
        return name
    try:
        return DIALECTS[name]
    except (KeyError, TypeError):
        raise UserError(f"autopilot = {name!r}: allowed {', '.join(DIALECTS)}") from None


def dialect_names() -> tuple[str, ...]:
    """The ``--autopilot`` names, in registry order."""
    return tuple(DIALECTS)
