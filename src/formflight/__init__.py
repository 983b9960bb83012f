"""formflight: leader-follower formation flight of quadrotors in motion-capture labs."""

__version__ = "0.1.0"
