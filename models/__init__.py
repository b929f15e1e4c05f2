"""Bayesian navigation models M0-M4: CMVAE with MC dropout, probabilistic policy ensembles, training, metrics."""
