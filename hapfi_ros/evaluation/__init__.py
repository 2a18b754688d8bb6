"""Scoring, shared by the commands and the nodes without training: the per-step metric and its tables
(``metrics``), the task outcomes of closed-loop rollouts (``outcomes``) and the recorded plan bag
(``recording``)."""
