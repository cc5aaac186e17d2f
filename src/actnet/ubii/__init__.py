"""Ubi Interact integration: actnet as a client of a Ubi master node (see docs/UBII.md)."""
