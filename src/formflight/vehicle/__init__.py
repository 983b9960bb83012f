"""The vehicle side: what flies. The airframe's parameters, mixer and motors
(:mod:`.airframe`), the rigid-body model of eqs 1-6 (:mod:`.dynamics`) and the onboard
autopilot that flies attitude setpoints (:mod:`.autopilot`). Imports nothing of the ground
side, the worlds or the studies (``tests/test_architecture.py``)."""
