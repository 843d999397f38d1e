"""Surface fusion: the TSDF volume (tsdf.TsdfVolume) and Poisson meshing."""
