"""ecopilot: haptic shared steering platform (Pano et al., IFAC AAC 2019).

Each sub-package is one room: a pure numerical core importable without zenoh, and,
for rooms that run as a process, a thin ``node.py`` that wires the core to the bus.
"""

__version__ = "0.1.0"
