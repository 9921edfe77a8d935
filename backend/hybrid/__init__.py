"""Hybrid simulation: alpha-OS with the I-modification (report §2.3.2),
the model file, ground motions, numerical and experimental substructures and
the coordinator that steps them."""
