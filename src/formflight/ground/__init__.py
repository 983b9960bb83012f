"""The ground station's law, the same in all three worlds: velocity estimation from mocap
(eq 12-13, :mod:`.estimation`), the leader's path (:mod:`.trajectory`), the formation
geometry (eq 14-15, :mod:`.formation`), position and sliding-mode control (eq 9-11, 16-17,
:mod:`.control`), the mission phases (:mod:`.mission`) and the safety rules
(:mod:`.safety`). Imports no world and no study."""
