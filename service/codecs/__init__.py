"""Decoders of the images a request carries (depth and ROI mask)."""
