"""Bound rules on batches of boxes, each bound sound in float64 as it stands (docs/verifier.md).

Everything here works on a ``BoundNet`` (``net``): a ``Network`` with a spec matrix folded into its last layer and
the input box mapped onto the unit cube of its free dimensions, in float64 torch tensors, with a rounding margin
for every layer derived from the magnitudes actually computed, so callers compare bounds with 0 directly. A batch of
boxes is a pair ``lower, upper`` of shape (B, d) inside [0, 1]^d. The modules, one concept each:

- ``rounding``: the unit roundoff and Higham's gamma, from which every margin is built;
- ``activations``: one object per activation (value, interval, linear relaxation, exactness, slope bound);
- ``net``: ``BoundNet`` and its margins;
- ``interval``: IBP; ``linear``: CROWN (optionally with optimised ReLU lower slopes, alpha-CROWN);
- ``halfspace``: rigorous half-space volumes of the unit cube (partial credit for undecided boxes);
- ``conjunction``: a group of rows refuted by a convex combination of their linear upper bounds;
- ``slabs``: the dyadic end slices of a box on which those bounds refute every open group;
- ``refine``: alpha-CROWN on the boxes CROWN nearly decides (decision searches);
- ``rules``: ``RULES`` as the branch-and-bound drivers see them, and ``decide_boxes`` composing them.

The branch-and-bound drivers live in ``verify.py`` (input splitting).
"""

from crop_verify.bounds.activations import ACTIVATIONS, Activation, Relaxation, relaxation, relaxation_gap
from crop_verify.bounds.halfspace import exact_share_possible, halfspace_share
from crop_verify.bounds.interval import IntervalBounds, ibp, sensitivity
from crop_verify.bounds.linear import LinearBounds, alpha_crown, crown
from crop_verify.bounds.net import BoundNet
from crop_verify.bounds.rounding import DTYPE, UNIT, gamma, outward_float32
from crop_verify.bounds.rules import RULES, BoundRule, decide_boxes

__all__ = ["ACTIVATIONS", "DTYPE", "RULES", "UNIT", "Activation", "BoundNet", "BoundRule", "IntervalBounds",
           "LinearBounds", "Relaxation", "alpha_crown", "crown", "decide_boxes", "exact_share_possible", "gamma",
           "halfspace_share", "ibp", "outward_float32", "relaxation", "relaxation_gap", "sensitivity"]
