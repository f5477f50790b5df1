"""Trajectory data: collection under the backup policy, storage, import of recorded logs."""

from kcbf.data.collect import collect_backup_data, extend_with_backup, sample_box
from kcbf.data.dataset import TrajectoryDataset, load_dataset
from kcbf.data.mat_import import load_mat_trajectories

__all__ = [
    "TrajectoryDataset",
    "collect_backup_data",
    "extend_with_backup",
    "load_dataset",
    "load_mat_trajectories",
    "sample_box",
]
