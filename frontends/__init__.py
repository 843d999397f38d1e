"""endofuse front ends: frame sources, calibration readers, the Rerun sink and the CLI."""
