"""Train trajectories indexed by the words of their input view.

A query text (a plan, a compact action list) finds the train trajectories whose
same view shares the most words with it: Jaccard overlap of the word multisets
(commas are separators), ties to the first trajectory in record order; with
``retrieval="steps_idf"`` (:data:`alfsum_jax.data.views.RETRIEVALS`) whole steps
are keys too and every key weighs its inverse document frequency, which finds
trajectories that did the same things to the same objects (the PDDL -> summary
floor: .483 R-L against .440 by words). The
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
    self,
    trajectories: list[Trajectory],
    name: str = "<memory>",
    navigation: bool = False,
    retrieval: str = "words",
  ):
    if not trajectories:
      raise ValueError(f"retrieval index {name}: no trajectories")
    self.trajectories = trajectories
    self.name = name
    self.navigation = navigation  # how queries are bagged: as the trajectories' words were
    self.retrieval = retrieval
    self._cache: dict[tuple[str, int], list[tuple[Trajectory, float]]] = {}
    self._index = views.BagIndex.of([t.words for t in trajectories], retrieval)  # data.mixture's

  @classmethod
  def open(
    cls,
    data_dir: str,
    source_view: str,
    target_view: str,
    split: str = "train",
    navigation: bool = False,
    retrieval: str = "words",
  ) -> TrainIndex:
    """The ``split`` shards of ``data_dir``, ``source_view`` -> ``target_view``.

    ``navigation``: count navigation steps and run lengths too (:func:`bag`);
    ``retrieval``: the keys and their weights (:data:`alfsum_jax.data.views.RETRIEVALS`).
    """
    trajectories = [
      Trajectory(task, views.retrieval_bag(source, retrieval, navigation), targets)
      for task, ((source,), targets) in shards.trajectories(
        data_dir, split, (source_view,), target_view
      ).items()
    ]
    name = f"{data_dir}/{split} ({source_view} -> {target_view}, by {retrieval})"
    return cls(trajectories, name=name, navigation=navigation, retrieval=retrieval)

  def neighbours(self, text: str, k: int) -> list[tuple[Trajectory, float]]:
    """The ``k`` trajectories most like ``text`` and their overlaps, nearest first (ties in
    record order)."""
    if k < 1:
      raise ValueError(f"retrieval index {self.name}: k must be >= 1, got {k}")
    key = (text, k)
    if key not in self._cache:
      query = views.retrieval_bag(text, self.retrieval, self.navigation)
      found, score = self._index.ranked(query, k)
      self._cache[key] = [(self.trajectories[i], float(s)) for i, s in zip(found, score)]
    return self._cache[key]

  def nearest(self, text: str, k: int) -> list[Trajectory]:
    """The ``k`` trajectories most like ``text``, nearest first (ties in record order)."""
    return [t for t, _ in self.neighbours(text, k)]

  def targets(self, text: str, k: int) -> list[str]:
    """The distinct annotation targets of the ``k`` nearest trajectories, nearest first."""
    return list(dict.fromkeys(t for traj in self.nearest(text, k) for t in traj.targets))

  def weighted_targets(self, text: str, k: int, sharpness: float = 0.0) -> dict[str, float]:
    """:meth:`targets` -> weight: the overlap of the nearest trajectory holding the target,
    to the power ``sharpness`` (0: every target 1; larger: the nearest neighbours' phrasings
    count more than the 10th's)."""
    if sharpness < 0:
      raise ValueError(f"retrieval index {self.name}: sharpness must be >= 0, got {sharpness}")
    return {
      target: score**sharpness if sharpness else 1.0
      for target, (score, _) in self.nearest_targets(text, k).items()
    }

  def nearest_targets(self, text: str, k: int) -> dict[str, tuple[float, int]]:
    """:meth:`targets` -> ``(overlap, rank)`` of the nearest trajectory holding the target
    (rank 0: the nearest); the targets of the ``j < k`` nearest are this dict's first ones."""
    found: dict[str, tuple[float, int]] = {}
    for rank, (traj, score) in enumerate(self.neighbours(text, k)):
      for target in traj.targets:
        found.setdefault(target, (score, rank))
    return found


@functools.lru_cache(maxsize=4)
def train_index(
  data_dir: str, source_view: str, target_view: str, retrieval: str = "words"
) -> TrainIndex:
  """:meth:`TrainIndex.open` of ``data_dir``'s train split, opened once per process."""
  return TrainIndex.open(data_dir, source_view, target_view, retrieval=retrieval)
