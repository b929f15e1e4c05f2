"""Companion-computer side: mission config, camera feed, Bayesian pipeline, gating, vehicle link, flight log."""
