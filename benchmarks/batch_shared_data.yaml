# The real sequences of ../shared/data under three configurations (README, "Batch runs"):
#   kinect-slam batch benchmarks/batch_shared_data.yaml     # from the project folder
# Paths are relative to this file; results go to results/batch_shared_data.
sequences:
  - ../../shared/data/rgbd_dataset_freiburg3_teddy_0-149
  - ../../shared/data/rgbd_dataset_freiburg1_rpy_0-199
  - ../../shared/data/rgbd_dataset_freiburg3_teddy_0-39.bag
configurations:
  default: {}
  odometry-only: {loop_closure.enabled: false}
  sift: {features.type: sift}
