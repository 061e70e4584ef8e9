"""The training engine: the options and the run configuration, the recipes, the
networks' assembly, the step, the objectives, the trainer, its hooks and its
checkpoints. Above mfdgeo.data; imports nothing of mfdgeo.tasks or mfdgeo.cli."""
