"""aosim: end-to-end adaptive optics simulation as services on a Zenoh bus."""

__version__ = "0.1.0"
