"""TMSP predictor."""
