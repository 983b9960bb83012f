"""formflight: leader-follower formation flight of quadrotors in motion-capture labs.

Importing the package does nothing else: the compile cache is configured by the modules
that compile (:mod:`formflight.cache`)."""

__version__ = "0.1.0"
