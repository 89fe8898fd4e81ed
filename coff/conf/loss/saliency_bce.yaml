# Predator's class-balanced BCE of the saliency (matchability) scores (SPEC_PREDATOR 4.2).
name: saliency_bce
matchability_radius: 0.05
