"""gcs: the ground station (live view, tlog, formation commands), run files and figures.

See docs/GCS.md; wire details in docs/WIRE.md.
"""
