"""Inverse problems on top of jaxsph: calibration, losses and sweeps.

A stub package until the issue 'Inverse problems' lands; it installs with jaxsph and
uses only jaxsph's public API.
"""
