"""Closed-loop simulation of the concrete network with the refined controllers, the chunked Monte
Carlo and its confidence intervals.
"""
