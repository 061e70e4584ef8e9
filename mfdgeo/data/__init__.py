"""The data layer: datasets in their real on-disk layouts (KITTI raw, Cityscapes),
the synthetic scenes and their motion truth, the stored masks and split files.
Imports nothing of mfdgeo.engine, mfdgeo.tasks or mfdgeo.cli."""
