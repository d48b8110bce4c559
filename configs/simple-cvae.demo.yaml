# The Simple CVAE baseline (road raster only, no occupancy input),
# as `bivo demo` trains it for Table I: on the demo's 40-scene synthetic cache (made by
# `make demo`), 3 epochs of batches of 128 on the CPU, Adam lr 1e-3 (the demo's and
# `bivo evaluate elbo`'s rate, docs/models.md: it reaches in 3 epochs what 3e-4 reaches in 10).
#
#   bivo fit --config configs/simple-cvae.demo.yaml [--data.cache OTHER.zarr] [--seed_everything S]
#
# Logs and checkpoints: runs/simple-cvae/version_N/ (best by val/neg_elbo, and last.ckpt).
seed_everything: 0
trainer:
  default_root_dir: runs/simple-cvae
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10  # 40 batches per demo epoch: Lightning's 50 would log no training step, and warn
  max_epochs: 3
model:
  class_path: bivo.models.generator.TrajectoryGenerator
  init_args:
    lr: 0.001
data:
  class_path: bivo.data.datamodules.GeneratorDataModule
  init_args:
    cache: runs/demo/cache/synth.zarr
    conditioning: none
    batch_size: 128
    num_workers: 0
checkpoint:
  monitor: val/neg_elbo  # -ELBO per trajectory (nats), Table I's quantity
  mode: min
  save_last: true
