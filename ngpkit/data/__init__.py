"""ngpkit.data"""
