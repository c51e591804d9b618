"""tifusion.solvers"""
