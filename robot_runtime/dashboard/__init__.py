"""The dashboard: the brain's telemetry into rerun (live native viewer, web viewer or .rrd).

``scene`` is pure geometry, ``logger`` turns trace rows into rerun entities, ``app`` is the
dashboard process, ``cli`` its command line, ``attach`` the one-command ``sim --dashboard``
(publishes and spawns only: rerun stays out of the control process).  See
``docs/dashboard.md``.
"""

# Defaults shared by the command line and the process; here so that parsing arguments imports
# neither rerun nor zenoh.
#: The body's endpoint (``robot_runtime.transport.link.DEFAULT_ENDPOINT``).
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
#: Rate of the 3D and 2D entities in a recording (``--save``) (Hz of body time).
DEFAULT_VISUAL_HZ = 30.0
#: Rates of a live viewer (``--web``, ``--viewer``): the 3D and 2D entities, and the time
#: series (Hz of body time).  What a viewer without a GPU (software WebGL) keeps up with in
#: real time; a recording gets every row of the time series (see ``docs/dashboard.md``).
LIVE_VISUAL_HZ = 10.0
LIVE_PLOT_HZ = 20.0
#: How long rows gather before a live viewer gets them as one chunk per entity (s): a
#: viewer without a GPU ingests a few chunks per frame; it adds this much to the latency.
LIVE_BATCH_S = 0.5
#: The time window of a live viewer's plots (s before the time cursor): what a frame draws
#: (10 s: the viewer without a GPU ingested 1.12 and 1.23 of real time, against 1.06 and 0.75
#: with 20 s, in alternating runs of ``bench/dashboard_latency.py``).
LIVE_PLOT_WINDOW_S = 10.0
#: Memory limit of the served or spawned viewer (rerun's syntax).
DEFAULT_MEMORY_LIMIT = "25%"
#: HTTP port of the web viewer and port of the viewer's gRPC server.
DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876
