"""What runs trained networks: evaluation, the inconsistency masks (stage 3),
prediction, the diagnosis, and the pipeline's stages and report. Above
mfdgeo.engine; imports nothing of mfdgeo.cli."""
