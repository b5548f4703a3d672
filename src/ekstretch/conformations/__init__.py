"""Conformations of stretched DNA learned from the twin's ground truth (``ekstretch classify``).

* :mod:`~ekstretch.conformations.labels` — the classes and the geometric truth rule;
* :mod:`~ekstretch.conformations.truth` — per-frame truth labels from the true chains a twin
  run records beside each molecule (``truth_chain.parquet``);
* :mod:`~ekstretch.conformations.twin` — labelled twin runs (``ekstretch stretch`` on the twin);
* :mod:`~ekstretch.conformations.features` — what a real experiment has, as features;
* :mod:`~ekstretch.conformations.model` — the shipped classifier (no pickle);
* :mod:`~ekstretch.conformations.fit`, :mod:`~ekstretch.conformations.plan`,
  :mod:`~ekstretch.conformations.train` — training sets, the plan of twin runs and
  ``python -m ekstretch.conformations.train``;
* :mod:`~ekstretch.conformations.apply` — labelling a run's molecules (``ekstretch classify``);
* :mod:`~ekstretch.conformations.explore` — unsupervised view of a run's dynamics.

The submodules are imported on use (scikit-learn only for training).
"""

__all__ = ["apply", "explore", "features", "fit", "labels", "model", "plan", "train", "truth",
           "twin"]
