"""Training MVSAnywhere: the official recipe on current PyTorch, from one CPU to many GPUs.

One short module per component: ``data`` (scenes, items, samples), ``augment`` (crop, colour,
depth-range perturbation), ``sampling`` (the stateless, rank-sharded batch schedule), ``hooks``
(what training needs from the inference network, installed from outside), ``step`` (forward and
loss), ``optim`` (AdamW groups, schedule, freezing), ``checkpoints`` (resumable files that
``mvsa.load_model`` reads), ``distributed`` (torchrun / DDP), ``validation`` (RMVD metrics and
previews), ``logs`` (TensorBoard, metrics.jsonl), ``loop`` (:func:`train`), ``config``
(:class:`TrainConfig`). The command line is ``mvsa_splat train-mvsa``.
"""

from __future__ import annotations

from mvsa.training.config import TrainConfig
from mvsa.training.data import Scene, TrainingData, TrainingDataError, View
from mvsa.training.loop import TrainingError, train

__all__ = ["Scene", "TrainConfig", "TrainingData", "TrainingDataError", "TrainingError", "View", "train"]
