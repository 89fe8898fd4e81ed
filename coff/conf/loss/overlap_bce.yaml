# Predator's class-balanced BCE of the overlap scores (SPEC_PREDATOR 4.1).
name: overlap_bce
