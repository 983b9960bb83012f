"""The world outside the law: motion capture (:mod:`.mocap`: real systems through
``motioncapture``, NatNet, the vision relay, and the simulated mocap) and the links to the
vehicles (:mod:`.link`: MAVLink, radios, frames, autopilot parameters, and the simulated
radio). Imports no world, no law and no study."""
