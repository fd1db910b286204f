"""Evaluation: consistency statistics (NEES, NIS), trajectory errors, Monte-Carlo studies."""
