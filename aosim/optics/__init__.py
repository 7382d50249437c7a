"""Shared physics in plain numpy, no I/O: pupils, turbulence, propagation, Shack-Hartmann sensing, PSF theory."""
