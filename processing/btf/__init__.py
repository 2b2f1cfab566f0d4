"""The BTF as statistics: the measured set, the stats BTF file, interpolation over light and
view, and the reconstruction engine (Ngan & Durand Sec. 3.2)."""
