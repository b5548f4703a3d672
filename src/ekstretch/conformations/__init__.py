"""Conformations of stretched DNA learned from the twin's ground truth.

* :mod:`~ekstretch.conformations.labels` — the classes and the geometric truth rule;
* :mod:`~ekstretch.conformations.twin` — labelled twin runs (true chains per frame);
* :mod:`~ekstretch.conformations.features` — what a real experiment has, as features;
* :mod:`~ekstretch.conformations.model` — the shipped classifier (no pickle);
* :mod:`~ekstretch.conformations.train` — ``python -m ekstretch.conformations.train``;
* :mod:`~ekstretch.conformations.explore` — unsupervised view of a run's dynamics.
"""
