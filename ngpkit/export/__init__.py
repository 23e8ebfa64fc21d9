"""ngpkit.export"""
