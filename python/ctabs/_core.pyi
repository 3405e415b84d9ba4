import numpy as np
from numpy.typing import NDArray

__version__: str

def sparse_llt_check(
    n: int,
    indptr: NDArray[np.int64],
    indices: NDArray[np.int64],
    data: NDArray[np.float64],
) -> bool: ...
