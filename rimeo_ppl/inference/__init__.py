"""Inference: exact ground-truth posteriors, Pyro MCMC, observation-model estimation."""
