"""Images in, detections out: signs, number reading, stereo depth. No I/O beyond what the caller hands in."""
