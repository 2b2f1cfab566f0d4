"""Files in and out: photos as the camera wrote them, OpenEXR, BTF folders and zips."""
