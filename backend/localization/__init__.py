"""Pure localization maths over typed measurements: no I/O, no FastAPI, no drivers."""
