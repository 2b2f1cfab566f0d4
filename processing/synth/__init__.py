"""Synthetic inputs with known ground truth: virtual materials and the virtual rig."""
