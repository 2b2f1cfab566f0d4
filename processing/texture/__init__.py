"""Texture statistics (Ngan & Durand Sec. 3.1): the steerable pyramid, histograms kept as
inverse CDFs, their blending and the histogram transfer."""
