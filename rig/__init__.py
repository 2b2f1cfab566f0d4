"""btfcap's hardware layer: cameras and shutter triggers."""
