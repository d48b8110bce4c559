# The DriverSensor on nuScenes trainval (cache/nuscenes.zarr from `bivo preprocess`): every
# visible GPU (DDP when there are several), 5 epochs of batches of 256 per GPU, the
# People-as-Sensors hyperparameters (100 latent classes, Adam lr 1e-3; the model's defaults).
#
#   bivo fit --config configs/driver-sensor.trainval.yaml [--trainer.devices 4] [--trainer.num_nodes 2]
#
# Logs and checkpoints: runs/driver-sensor/version_N/ (best by val/mse, and last.ckpt).
seed_everything: 0
trainer:
  default_root_dir: runs/driver-sensor
  accelerator: auto
  devices: auto
  max_epochs: 5
model:
  class_path: bivo.models.driver_sensor.DriverSensor
  init_args:
    num_classes: 100
    lr: 0.001
data:
  class_path: bivo.data.datamodules.DriverSensorDataModule
  init_args:
    cache: cache/nuscenes.zarr
    batch_size: 256
    num_workers: 4
checkpoint:
  monitor: val/mse  # Brier score of the predicted occupancy, the probabilities bivo fuse fuses
  mode: min
  save_last: true
