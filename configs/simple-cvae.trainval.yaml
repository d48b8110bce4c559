# The Simple CVAE baseline (road raster only, no occupancy input),
# on nuScenes trainval (cache/nuscenes.zarr from `bivo preprocess`), as the paper trains it:
# 5 epochs, Adam lr 3e-4; batches of 128 per GPU, every visible GPU (DDP when there are several).
#
#   bivo fit --config configs/simple-cvae.trainval.yaml [--trainer.devices 4] [--trainer.num_nodes 2]
#
# Logs and checkpoints: runs/simple-cvae/version_N/ (best by val/neg_elbo, and last.ckpt).
seed_everything: 0
trainer:
  default_root_dir: runs/simple-cvae
  accelerator: auto
  devices: auto
  max_epochs: 5
model:
  class_path: bivo.models.generator.TrajectoryGenerator
  init_args:
    lr: 0.0003
data:
  class_path: bivo.data.datamodules.GeneratorDataModule
  init_args:
    cache: cache/nuscenes.zarr
    conditioning: none
    batch_size: 128
    num_workers: 4
checkpoint:
  monitor: val/neg_elbo  # -ELBO per trajectory (nats), Table I's quantity
  mode: min
  save_last: true
