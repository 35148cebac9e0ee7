"""Device drivers: sans-I/O codecs and thin pyserial/OpenCV transports. Imports nothing from `backend`."""
