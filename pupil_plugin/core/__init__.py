"""The pure perception core (numpy + cv2 only): markers, localisation, eye events, goals, the pipeline."""
