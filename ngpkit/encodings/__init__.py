"""ngpkit.encodings"""
