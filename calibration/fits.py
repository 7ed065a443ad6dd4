"""Calibration products as FITS files (astropy), with headers that say how they were made."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from calibration.two_step import Calibration

FORMAT_VERSION = 1
_ARRAYS = ("valid", "reference", "zonal_im", "m2c", "modal_im", "flat")


class CalibrationFileError(RuntimeError):
    """A calibration file is missing, unreadable or incomplete."""


def _card(key: str) -> str:
    return ("HIERARCH " + key) if len(key) > 8 else key


def save_calibration(path: str | Path, cal: Calibration) -> Path:
    """Write ``cal`` to ``path`` (one image HDU per product, metadata in the primary header)."""
    path = Path(path)
    from astropy.io import fits  # astropy loads when a file is read or written, not in every node

    primary = fits.PrimaryHDU()
    h = primary.header
    h["GHOSTCAL"] = (FORMAT_VERSION, "ghost calibration format version")
    for k, v in sorted(cal.meta.items()):
        if isinstance(v, (bool, int, float, str, np.integer, np.floating)):
            h[_card(k.upper())] = v
    hdus = [primary]
    for name in _ARRAYS:
        arr = getattr(cal, name)
        arr = arr.astype(np.uint8) if arr.dtype == bool else arr
        hdus.append(fits.ImageHDU(arr, name=name.upper()))
    path.parent.mkdir(parents=True, exist_ok=True)
    fits.HDUList(hdus).writeto(path, overwrite=True)
    return path


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration; raises CalibrationFileError with the reason if unusable."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationFileError(f"calibration file not found: {path}")
    from astropy.io import fits

    try:
        with fits.open(path, memmap=False) as hdul:
            h = hdul[0].header
            if h.get("GHOSTCAL") != FORMAT_VERSION:
                raise CalibrationFileError(f"{path}: not a ghost calibration (format {h.get('GHOSTCAL')})")
            arrays = {}
            for name in _ARRAYS:
                if name.upper() not in hdul:
                    raise CalibrationFileError(f"{path}: missing extension {name.upper()}")
                arrays[name] = np.array(hdul[name.upper()].data)
            meta = {k.lower(): h[k] for k in h if k not in ("SIMPLE", "BITPIX", "NAXIS", "EXTEND", "GHOSTCAL")}
    except CalibrationFileError:
        raise
    except Exception as exc:  # astropy raises many types for a corrupt file
        raise CalibrationFileError(f"{path}: unreadable calibration ({exc})") from exc
    arrays["valid"] = arrays["valid"].astype(bool)
    n_valid = int(arrays["valid"].sum())
    if arrays["reference"].shape != (n_valid,) or arrays["modal_im"].shape[0] != n_valid:
        raise CalibrationFileError(f"{path}: products do not match the valid-pixel mask")
    return Calibration(meta=meta, **arrays)
