"""Errors of the place_recognition library (no dependency on mrslam)."""


class PlaceRecognitionError(ValueError):
    """Bad input to place recognition: a malformed vocabulary file, wrong shapes, ..."""
