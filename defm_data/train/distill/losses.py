"""Per-student distillation losses against the shared teacher targets, as in pretraining but without masking:

* ``dino_local``: every local crop vs every teacher global crop; ``dino_global``: student global crop i vs teacher
  crop j ≠ i (DINOv2/v3; ``dino.same_view_global`` also pairs i with i); both ÷ the number of pairs;
* ``koleo`` on the student's global feature per global crop;
* ``ibot``: mean CE over **all** patches of both global crops between the student's F/16 map (resampled bilinearly
  to the teacher grid when the sizes differ) and the teacher's patch tokens (``ibot.patch_fraction`` < 1 takes a
  random subset of positions per image instead, shared by teacher and students, to bound the memory of
  131072-prototype logits; DINOv3 likewise evaluates its unmasked students at sampled positions only).
"""
from __future__ import annotations

from typing import Any, Mapping

from torch import Tensor

from ...loss import DINOLoss, KoLeoLoss, iBOTPatchLoss


class DistillLosses:
    """Per-student losses against the shared teacher targets (see the module docstring)."""

    def __init__(self, cfg: Mapping[str, Any]):
        self.cfg = cfg
        self.ng, self.nl = int(cfg["crops"]["n_global"]), int(cfg["crops"]["n_local"])
        self.same_view = bool(cfg["dino"]["same_view_global"])
        st = float(cfg["student_temp"])
        self.dino = DINOLoss(st)
        self.ibot = iBOTPatchLoss(st)
        self.koleo = KoLeoLoss()
        self.w_dino, self.w_ibot = float(cfg["dino"]["loss_weight"]), float(cfg["ibot"]["loss_weight"])
        self.w_koleo = float(cfg["dino"]["koleo_loss_weight"])

    def __call__(self, s: Mapping[str, Tensor], cls_t: Tensor, patch_t: Tensor) -> dict[str, Tensor]:
        ng, nl = self.ng, self.nl
        n_terms = nl * ng + (ng * ng if self.same_view else ng * (ng - 1))
        teacher_crops = cls_t.chunk(ng)
        zero = cls_t.new_zeros(())
        dino_local = (self.dino(s["local_logits"].float().chunk(nl), teacher_crops) / n_terms
                      if nl and "local_logits" in s else zero)
        dino_global = (self.dino(s["global_logits"].float().chunk(ng), teacher_crops,
                                 skip_same_crop=not self.same_view) / n_terms if n_terms > nl * ng else zero)
        koleo = (self.w_koleo * sum(self.koleo(c) for c in s["global"].float().chunk(ng))
                 if self.w_koleo > 0 else zero)
        n_img = s["global"].shape[0]
        per_img = patch_t.shape[0] // n_img
        weights = patch_t.new_full((patch_t.shape[0],), 1.0 / per_img)  # no masking: every patch, mean per image
        ibot = self.ibot(s["patch_logits"].float(), patch_t, weights, n_images=n_img)
        total = self.w_dino * (dino_local + dino_global) + koleo + self.w_ibot * ibot
        return {"loss": total, "dino_local_crops_loss": dino_local, "dino_global_crops_loss": dino_global,
                "koleo_loss": koleo, "ibot_loss": ibot}
