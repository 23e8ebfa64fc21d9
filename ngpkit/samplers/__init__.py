"""ngpkit.samplers"""
