"""services/fpga_bridge: Shack-Hartmann WFS with centroiding on a device process (stage: FPGABridgeWFS).

The centroiding runs on an (emulated) fixed-point FPGA device in its own process, over the versioned
protocol of PROTOCOL.md.
"""

from .stage import FPGABridgeParams, FPGABridgeWFS

__all__ = ["FPGABridgeParams", "FPGABridgeWFS"]
