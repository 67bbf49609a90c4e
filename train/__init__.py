"""Training, in wings over two shared floors: `train.common` (the run shell, config base,
logger, export, curves) and `train.data` (training formations, collection, data sets, scoring),
then one sub-package per method (imitation, offline, gains, ppo, rllib, benchmarl) that imports
no other method. `train.registry` lists the trainers; `train.cli` runs them."""
