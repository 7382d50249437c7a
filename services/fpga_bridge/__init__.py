"""services/fpga_bridge: Shack-Hartmann WFS with centroiding on a (emulated) fixed-point FPGA device
in its own process, over the versioned protocol of PROTOCOL.md (stage: FPGABridgeWFS)."""

from aosim.services.fpga_bridge.stage import FPGABridgeParams, FPGABridgeWFS

__all__ = ["FPGABridgeParams", "FPGABridgeWFS"]
