"""What leaves the program: exports, reports, preview renders, and validation against a BTF."""
