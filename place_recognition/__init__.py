"""Place recognition: vocabulary tree, BoW/TF-IDF, (distributed) inverted index,
candidate selection and geometric verification. No networking, no GTSAM."""

from place_recognition.errors import PlaceRecognitionError

__all__ = ["PlaceRecognitionError"]
