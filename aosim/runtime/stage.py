"""Former home of the stage contract, now :mod:`aosim.stage` (``aosim.Stage``); kept so that
``from aosim.runtime.stage import ...`` in existing stages goes on working."""

from aosim.stage import In, InputFrame, Out, Output, PortSpec, RunInfo, Stage, StageContext

__all__ = ["In", "InputFrame", "Out", "Output", "PortSpec", "RunInfo", "Stage", "StageContext"]
