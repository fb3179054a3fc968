"""The Smits reflection model: parameters, lobes, kernels, layering."""
