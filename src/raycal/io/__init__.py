"""File formats and interop: the model file (:mod:`.modelfile`), OpenCV (:mod:`.opencv`)."""
