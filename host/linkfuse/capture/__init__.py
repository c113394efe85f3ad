"""Capture of the CAN stream into session folders, replay, and session rebuild."""
