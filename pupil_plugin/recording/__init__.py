"""Reading and writing Pupil Capture 3.x recordings (pure: msgpack, numpy, cv2)."""
