"""Emulated hardware that ships with btfcap: tests, demos and the docs drive the real backends
against it (a pyserial URL handler that records modem lines, a PTP responder as a pyusb
backend). Nothing in here is used with a real camera."""
