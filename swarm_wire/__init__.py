"""What the simulator, the fleet and the GCS agree on across processes (the shared contract):
the port scheme (ports.py), the Zenoh session (zenoh_session.py), the bus keys and the neighbour
state payload (codec.py) and the ground-truth stream (truth.py). It imports nothing from
simulator/, fleet/ or gcs/, so the simulator needs nothing from the floors above it.
"""
