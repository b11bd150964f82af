"""Fitting the model to landmarks."""
