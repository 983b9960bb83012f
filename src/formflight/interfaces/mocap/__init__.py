"""Motion capture: the frame type, a simulated Vicon, and (for the lab) real systems."""
