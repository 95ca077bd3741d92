"""drivers package: the real device drivers behind the HAL.

What every driver shares is here.
"""

#: How far (s) past its deadline a wait may be looked at before the lateness is taken for the
#: host's (the thread was descheduled), not the device's: such a wait gets one more timeout,
#: or, for a sensor's reader thread, its silence is not yet the sensor's.
HOST_STALL_S = 0.02
