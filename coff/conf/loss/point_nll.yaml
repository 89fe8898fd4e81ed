# L_fine (SPEC 9.4): NLL of the GT point matches (and dustbin slack) on the Sinkhorn log-assignment.
name: point_nll
positive_radius: 0.05    # metres: GT-aligned points closer than this are matches
