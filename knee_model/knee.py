"""The model's parameters: the knee stiffness, the graft and the cartilage layer.

``K_joint = K_knee + K_layer + K_ACL`` (Loch et al. 1992, eq 9). The one description of a knee
lives in the foundation, :mod:`kneerig.knee` (shared with the specimen and the reduction); this
module re-exports it. The default knee is the paper's (``kneerig/data/loch1992.json``).
"""

from __future__ import annotations

from kneerig.knee import (Cartilage, Graft, Knee, cartilage_from_dict, graft_from_dict, knee_from_dict,
                          load_knee, paper_reference)

__all__ = ["Cartilage", "Graft", "Knee", "cartilage_from_dict", "graft_from_dict", "knee_from_dict",
           "load_knee", "paper_reference"]
