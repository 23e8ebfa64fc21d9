"""ngpkit.tasks"""
