"""Your own law (beyond the paper): a position-control law for the followers in formation,
written by the user as a Python function, compiled by numba with a declared signature over
the named state, chosen in the scenario by import path, and flown unchanged by the
simulator (``simulate``, ``compare``, ``sweep``) and the ground station (``fly``, also
against ``sitl``).

The contract (``docs/control.md``, "Your own law"; ``examples/consensus_law.py``)::

    from formflight.ground.law import formation_law, CS, CP, CH

    @formation_law
    def my_law(cs, cp, i, t, dt):   # -> (ax, ay, az) [m/s^2; world, z up]
        ...

- ``cs`` (N, CS.SIZE): every vehicle's controller state, read by name. The reference this
  tick (``CS.R``, ``CS.RV``, ``CS.RA``: position, velocity, feed-forward acceleration, chosen
  by the station for vehicle i's phase and geometry), the own estimates
  (``CS.OWN + CH.P``, ``CS.OWN + CH.OUT1``: position, velocity), the same for every other
  vehicle, and ``CS.LAW``: :data:`LAW_SLOTS` floats of vehicle i's own memory for the law.
- ``cp`` (N, CP.SIZE): the parameters (gains, mass, role, ...); ``i``: the follower;
  ``t`` [s] the station's clock; ``dt`` [s] the control period.
- It returns vehicle i's commanded acceleration. The station then applies the scenario's
  avoidance filter, the tilt and thrust limits and the attitude mapping, exactly as for its
  own law, and sends it.

It flies the followers in the formation phase only; take-off, join, landing and every
forced phase of the safety rules keep the station's own law (PID + sliding mode), as does
the leader. A law must not allocate (it runs 200 times a second per follower) and must
return finite numbers; the safety rules stay the last line behind it.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import _jit
from .._jit import _OPTIONS, inline_kernel, kernel
from .control import CP, ROLE_LEADER, acceleration_to_attitude
from .estimation import CH
from .mission import CS, PH_FORMATION, keep_apart, write_command

if TYPE_CHECKING:
    from collections.abc import Callable

    import numpy as np

__all__ = ["CH", "CP", "CS", "formation_law", "law_signature", "load_law"]

#: the slots of ``CS.LAW`` (a law's own memory per vehicle, zero at the start)
LAW_SLOTS = CS.widths["LAW"]


def law_signature() -> Any:
    """A law's numba signature (``LAW_SIGNATURE``): (cs, cp, i, t, dt) -> (ax, ay, az), the
    rows C-contiguous float64 (N, CS.SIZE) and (N, CP.SIZE), i int64, t and dt float64
    [s]. A function, so that importing this module imports no numba (laws run on the JIT:
    :mod:`formflight._jit`)."""
    from numba import types

    rows = types.Array(types.float64, 2, "C")
    return types.UniTuple(types.float64, 3)(rows, rows, types.int64, types.float64, types.float64)


def __getattr__(name: str) -> Any:
    if name == "LAW_SIGNATURE":  # the name laws' authors know, built on first use
        return law_signature()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def formation_law(fn: Callable[..., tuple[float, float, float]]) -> Any:
    """Decorator: compile ``fn`` as a formation law (``LAW_SIGNATURE``, cached on disk
    like formflight's own kernels) and mark it as one."""
    _jit.activate()
    from numba import njit

    compiled = njit(law_signature(), **_OPTIONS)(fn)
    compiled.formflight_law = True  # a mark load_law looks for
    return compiled


@inline_kernel
def law_flies(cs: np.ndarray, cp: np.ndarray, i: int) -> bool:
    """Whether a user's law flies vehicle i now: a follower, in the formation phase."""
    return int(cp[i, CP.ROLE]) != ROLE_LEADER and int(cs[i, CS.PHASE]) == PH_FORMATION


@kernel
def law_command(cs: np.ndarray, cp: np.ndarray, i: int, ax: float, ay: float, az: float) -> None:
    """Vehicle i's command from a law's acceleration [m/s^2; world]: the avoidance filter
    (when the scenario has it), the limits and the attitude mapping of
    :func:`formflight.ground.control.acceleration_to_attitude`, into ``CS.ACC`` and
    ``CS.CMD`` (what the link sends). Called after this tick's
    :func:`formflight.ground.mission.control_tick`, whose ``CS.AVOIDING`` says whether
    vehicle i filters its command now."""
    if cs[i, CS.AVOIDING] > 0.5:
        ax, ay, az = keep_apart(cs, cp, i, ax, ay, az)
    mass, g, tilt = cp[i, CP.MASS], cp[i, CP.G], cp[i, CP.TILT]
    qw, qx, qy, qz, thrust, ax, ay, az = acceleration_to_attitude(
        ax, ay, az, cp[i, CP.YAW], mass, g, tilt, cp[i, CP.AZMIN], cp[i, CP.AZMAX]
    )
    write_command(cs, i, ax, ay, az, 0.0, 0.0, qw, qx, qy, qz, thrust)  # (a law has no sliding variable)


def load_law(spec: str) -> Any:
    """The law named by ``spec``: ``"package.module:function"`` (importable) or
    ``"path/to/file.py:function"`` (a file; relative paths from the working folder, or
    from a scenario file's folder when the scenario file names it: ``load_scenario``).

    Raises:
        ValueError: naming what is wrong (the form, the file, the module, the function, or a
            function that is not a :func:`formation_law`).
    """
    where, sep, name = spec.rpartition(":")
    if not sep or not where or not name.isidentifier():
        raise ValueError("must be 'module:function' or 'path/to/file.py:function'")
    if where.endswith(".py"):
        path = Path(where).expanduser().resolve()
        if not path.is_file():
            raise ValueError(f"no such file {path}")
        key = "formflight_law_" + hashlib.sha1(str(path).encode()).hexdigest()[:12]
        module = sys.modules.get(key)
        if module is None:
            spec_ = importlib.util.spec_from_file_location(key, path)
            if spec_ is None or spec_.loader is None:
                raise ValueError(f"cannot import {path}")
            module = importlib.util.module_from_spec(spec_)
            sys.modules[key] = module
            try:
                spec_.loader.exec_module(module)
            except Exception as exc:
                del sys.modules[key]
                raise ValueError(f"importing {path} failed: {type(exc).__name__}: {exc}") from None
    else:
        try:
            module = importlib.import_module(where)
        except Exception as exc:
            raise ValueError(f"importing {where} failed: {type(exc).__name__}: {exc}") from None
    fn = getattr(module, name, None)
    if fn is None:
        raise ValueError(f"{where} has no {name}")
    if not getattr(fn, "formflight_law", False):
        raise ValueError(f"{name} is not decorated with formflight.ground.law.formation_law")
    return fn
