"""Screens: cheap checks of a learner's options on the board's splits and cycles, before they become
leaderboard rows (:mod:`~workbench.studies.screens.clone`, the DP behaviour clone alone)."""
