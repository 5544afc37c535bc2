"""Type stub for the compiled CSV formatter."""
import numpy as np

def format_value(v: float) -> str:
    """One value as the recorder writes it: 9 significant digits, '' for NaN/inf."""
def format_into(out: bytearray, block: np.ndarray, start: int, stop: int,
                columns: np.ndarray) -> int:
    """Rows start:stop, the columns (intp indices) as CSV lines at the start of out (grown
    when too small); the number of bytes written."""
def format_rows(block: np.ndarray, start: int, stop: int, ncols: int) -> bytes:
    """Rows start:stop, first ncols columns, as CSV lines."""
def format_columns(block: np.ndarray, start: int, stop: int, columns: object) -> bytes:
    """Rows start:stop, the columns (indices, in that order), as CSV lines."""
def json_messages(block: np.ndarray, start: int, stop: int, columns: np.ndarray,
                  keys: list[str]) -> list[bytes]:
    """Rows start:stop, the columns (intp indices), as JSON objects with those keys; values
    as the CSV writes them (9 significant digits), NaN/inf as null."""
