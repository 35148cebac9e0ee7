"""Tableside: the localization and operations service for restaurant service robots."""
