"""Perception on the drones: faces, face encodings and emotions in camera frames."""
