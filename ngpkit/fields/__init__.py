"""ngpkit.fields"""
