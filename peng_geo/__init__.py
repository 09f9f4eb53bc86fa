"""peng-geo: Pose-Enhanced Geo-Localisation. Where is this camera in the city, to the metre?"""
__version__ = "0.1.0"
