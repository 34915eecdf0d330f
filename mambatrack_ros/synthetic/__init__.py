"""Generated night UAV flights with exact ground truth (`night_flight`), rendered in linear light (`draw`)
and exposed by a night camera model (`sensor`).
"""
