"""ngpkit.render"""
