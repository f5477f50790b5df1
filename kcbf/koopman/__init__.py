"""Method side: the EDMD least-squares head and the linear lifted model z+ = A z, x = C_x z."""

from kcbf.koopman.edmd import fit_edmd, lifted_residuals
from kcbf.koopman.model import KoopmanModel

__all__ = ["KoopmanModel", "fit_edmd", "lifted_residuals"]
