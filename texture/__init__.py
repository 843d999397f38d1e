"""endofuse texturing: view scoring and selection, colour correction, atlas, bake, export."""
