"""endofuse compute core: tracking, pose graph, dense depth, fusion. No I/O, no rerun, no CLI."""
