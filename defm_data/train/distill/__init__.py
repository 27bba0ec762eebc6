"""Multi-student distillation from a frozen DeFM teacher: ``distill(cfg, build_loader, out_dir, teacher=...)``.

The DeFM paper's recipe (Sec. "Distillations"), with DINOv3's multi-student arrangement, on the training scaffold
(:mod:`defm_data.train.scaffold`). One module per concern:

* :mod:`.config` — the schema (shared sections + teacher, students, heads, losses, EMA, crops) and the student list;
* :mod:`.teacher` — the frozen teacher with its heads (loaded or seeded random), run once per batch; its logits
  become Sinkhorn-Knopp targets at the scheduled teacher temperature, shared by every student;
* :mod:`.crops` — the crop plan (teacher / ViT / CNN sizes, what the loader delivers) and patch sampling;
* :mod:`.students` — each student: encoder, DINO and iBOT heads as wide as the teacher's prototypes, its own AdamW,
  schedules, fp16 scaler and an EMA of its encoder, which is the exported model
  (``<out>/export/<student id>/model.{safetensors,json}``, loadable with :func:`defm_data.load_encoder`);
* :mod:`.losses` — DINO (local and global pairs), KoLeo and iBOT over every patch, without masking;
* :mod:`.data` — the MixtureStream loader at the plan's sizes; :mod:`.knn` — kNN monitors per input size;
* :mod:`.loop` — the task the scaffold runs, and :func:`distill`.
"""
from __future__ import annotations

from .config import DISTILL_DEFAULTS, StudentSpec, load_distill_config, parse_students, validate_distill
from .crops import CNN_MULTIPLE, CNN_PATCH_STRIDE, CropPlan, check_batch, cnn_local_size, crop_plan, resize_crops, \
    sample_patches
from .data import DistillCropTransform, mixture_loader
from .knn import KnnSets
from .losses import DistillLosses
from .loop import DistillTask, distill
from .students import DistillStudent, StudentRun, build_student, student_kind
from .teacher import FrozenTeacher, build_teacher, teacher_targets

__all__ = ["CNN_MULTIPLE", "CNN_PATCH_STRIDE", "DISTILL_DEFAULTS", "CropPlan", "DistillCropTransform",
           "DistillLosses", "DistillStudent", "DistillTask", "FrozenTeacher", "KnnSets", "StudentRun", "StudentSpec",
           "build_student", "build_teacher", "check_batch", "cnn_local_size", "crop_plan", "distill",
           "load_distill_config", "mixture_loader", "parse_students", "resize_crops", "sample_patches",
           "student_kind", "teacher_targets", "validate_distill"]
