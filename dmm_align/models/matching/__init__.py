"""Coarse-to-fine matching: patch pairs, fine formulations and the matchers built from them."""
