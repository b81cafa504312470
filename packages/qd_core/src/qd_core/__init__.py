"""qd_core: MAP-Elites over SMAX QMIX teams. So far: scoring (fitness and descriptors) and the
thesis' grid; the emitters and the evolve loop are still to come."""

__version__ = "0.1.0"
