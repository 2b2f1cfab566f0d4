"""``ptp://``: a camera over PTP (ISO 15740) on USB: the wire format (:mod:`.protocol`), the
USB transport (:mod:`.transport`) and the camera (:mod:`.camera`)."""
