"""The grid quantizer Π, the finite MDPs of the subsystems (Gaussian, affine and structured
kernels) and the internal inputs Ŵ of coupled abstractions.
"""
