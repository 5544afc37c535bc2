"""Type stub for the compiled CSV formatter."""
import numpy as np

def format_value(v: float) -> str:
    """One value as the recorder writes it: 9 significant digits, '' for NaN/inf."""
def format_rows(block: np.ndarray, start: int, stop: int, ncols: int) -> bytes:
    """Rows start:stop, first ncols columns, as CSV lines."""
