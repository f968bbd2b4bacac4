"""The shipped scenarios (package data): `formation-sitl sim paper` finds paper.toml here.

The TOML files are the data; this module only makes them installable with the package.
"""
