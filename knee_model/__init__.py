"""knee_model: the linear knee-ACL-cartilage model of Loch et al. (1992), K_joint = K_knee +
K_layer + K_ACL, and its predictions (motion, graft force, contact forces)."""
