# The DriverSensor as `bivo demo` trains it: on the demo's 40-scene synthetic cache (made by
# `make demo`), 2 epochs of batches of 256 on the CPU, the People-as-Sensors hyperparameters
# (100 latent classes, Adam lr 1e-3; the model's defaults).
#
#   bivo fit --config configs/driver-sensor.demo.yaml [--data.cache OTHER.zarr] [--trainer.max_epochs N]
#
# Logs and checkpoints: runs/driver-sensor/version_N/ (best by val/mse, and last.ckpt).
seed_everything: 0
trainer:
  default_root_dir: runs/driver-sensor
  accelerator: cpu
  devices: 1
  log_every_n_steps: 5  # 18 batches per demo epoch: Lightning's 50 would log no training step, and warn
  max_epochs: 2
model:
  class_path: bivo.models.driver_sensor.DriverSensor
  init_args:
    num_classes: 100
    lr: 0.001
data:
  class_path: bivo.data.datamodules.DriverSensorDataModule
  init_args:
    cache: runs/demo/cache/synth.zarr
    batch_size: 256
    num_workers: 0
checkpoint:
  monitor: val/mse  # Brier score of the predicted occupancy, the probabilities bivo fuse fuses
  mode: min
  save_last: true
