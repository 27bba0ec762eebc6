"""Self-distillation losses: DINO (cls), iBOT (masked patches), KoLeo, and the teacher's centering."""
from .dino import DINOLoss, TeacherCentering, soft_cross_entropy
from .ibot import iBOTPatchLoss
from .koleo import KoLeoLoss, koleo_loss
from .sinkhorn import sinkhorn_knopp

__all__ = ["DINOLoss", "TeacherCentering", "soft_cross_entropy", "iBOTPatchLoss", "KoLeoLoss", "koleo_loss",
           "sinkhorn_knopp"]
