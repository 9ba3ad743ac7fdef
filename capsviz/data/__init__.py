"""Expert demonstrations recorded as LeRobot datasets (format v3, local root, no hub)."""

from __future__ import annotations

from capsviz.data.recorder import DatasetExistsError, dataset_features, record_demos

__all__ = ["DatasetExistsError", "dataset_features", "record_demos"]
