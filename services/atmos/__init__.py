"""services/atmos: von Kármán infinite phase screens blown by the wind (stage: Atmosphere)."""

from .stage import Atmosphere, AtmosphereParams, LayerParams

__all__ = ["Atmosphere", "AtmosphereParams", "LayerParams"]
