"""The evaluation protocol (docs/design.md, "Evaluation protocol"): which views are held out and
how they are scored. No rendering logic of its own: it asks a task to render views."""

from ngpkit.evaluation.protocol import PROTOCOL, evaluate_views
from ngpkit.evaluation.validator import ViewValidator
from ngpkit.evaluation.views import HeldOut, held_out, pick_views, views_named

__all__ = ["PROTOCOL", "HeldOut", "ViewValidator", "evaluate_views", "held_out", "pick_views", "views_named"]
