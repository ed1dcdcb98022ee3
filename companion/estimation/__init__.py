"""Detections + attitude -> metric target: frames, attitude buffer, solvers, tracking.

Pure algorithms: nothing here reads a clock, a socket or a file on the hot path, and nothing
imports `companion.link`.
"""
