"""The three worlds that run the one ground law: the simulator (:mod:`.loop`, the compiled
event loop; :mod:`.sim`, a run with its randomness; :mod:`.batch`, many runs), the
simulated lab on loopback (:mod:`.sitl`) and the ground station that flies real vehicles
(:mod:`.station`). :mod:`.packing` packs a scenario the same way for all of them."""
