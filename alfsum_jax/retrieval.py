"""Train trajectories indexed by the words of their input view.

A query text (a plan, a compact action list) finds the train trajectories whose
same view shares the most words with it: Jaccard overlap of the word multisets
(commas are separators), ties to the first trajectory in record order. The
words are those that say what was done to which objects: navigation steps
(``MoveAhead``, ``RotateLeft``, ...) and the repeat counts of compact actions
(``x11``) are left out unless asked for (``navigation``), or they would
outweigh the few interactions of an action log (the floor of actions -> summary:
.418 R-L with them, .447 without; for instructions, which say where to walk,
they help a little: .428 with, .423 without). Two
users: the retrieval floor (:mod:`alfsum_jax.baselines`: the nearest
trajectory's first annotation) and minimum-Bayes-risk decoding with retrieved
hypotheses (``decode.retrieved = K``: the annotations of the K nearest train
trajectories join the model's candidates, and the model's own samples still
decide; :func:`alfsum_jax.evaluation.choose_candidates`).
"""

from __future__ import annotations

import collections
import dataclasses
import functools

from alfsum_jax.data import shards, views

__all__ = ["TrainIndex", "Trajectory", "bag", "overlap", "train_index"]


bag, overlap = views.bag, views.overlap  # the words a trajectory is found by, and their likeness


@dataclasses.dataclass(frozen=True)
class Trajectory:
  """One train trajectory: its input's words and its annotations' targets by ``repeat_idx``."""

  task: str
  words: collections.Counter
  targets: tuple[str, ...]


class TrainIndex:
  """The trajectories of a split, searchable by input words (see the module docstring)."""

  def __init__(
    self, trajectories: list[Trajectory], name: str = "<memory>", navigation: bool = False
  ):
    if not trajectories:
      raise ValueError(f"retrieval index {name}: no trajectories")
    self.trajectories = trajectories
    self.name = name
    self.navigation = navigation  # how queries are bagged: as the trajectories' words were
    self._cache: dict[tuple[str, int], list[Trajectory]] = {}
    self._index = views.BagIndex([t.words for t in trajectories])  # the search data.mixture runs

  @classmethod
  def open(
    cls,
    data_dir: str,
    source_view: str,
    target_view: str,
    split: str = "train",
    navigation: bool = False,
  ) -> TrainIndex:
    """The ``split`` shards of ``data_dir``, ``source_view`` -> ``target_view``.

    ``navigation``: count navigation steps and run lengths too (:func:`bag`).
    """
    trajectories = [
      Trajectory(task, bag(source, navigation), targets)
      for task, ((source,), targets) in shards.trajectories(
        data_dir, split, (source_view,), target_view
      ).items()
    ]
    name = f"{data_dir}/{split} ({source_view} -> {target_view})"
    return cls(trajectories, name=name, navigation=navigation)

  def nearest(self, text: str, k: int) -> list[Trajectory]:
    """The ``k`` trajectories most like ``text``, nearest first (ties in record order)."""
    if k < 1:
      raise ValueError(f"retrieval index {self.name}: k must be >= 1, got {k}")
    key = (text, k)
    if key not in self._cache:
      found = self._index.nearest(bag(text, self.navigation), k)
      self._cache[key] = [self.trajectories[i] for i in found]
    return self._cache[key]

  def targets(self, text: str, k: int) -> list[str]:
    """The distinct annotation targets of the ``k`` nearest trajectories, nearest first."""
    return list(dict.fromkeys(t for traj in self.nearest(text, k) for t in traj.targets))


@functools.lru_cache(maxsize=4)
def train_index(data_dir: str, source_view: str, target_view: str) -> TrainIndex:
  """:meth:`TrainIndex.open` of ``data_dir``'s train split, opened once per process."""
  return TrainIndex.open(data_dir, source_view, target_view)
