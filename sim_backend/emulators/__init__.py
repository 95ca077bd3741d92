"""Byte-exact device emulators driven by the simulation (the hardware-in-the-loop path).

Each emulator speaks its device's wire protocol on a real transport (a pty for serial
devices), written independently of ``drivers/`` so that the two check each other.
"""
