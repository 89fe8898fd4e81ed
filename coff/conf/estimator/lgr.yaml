# Local-to-global registration (SPEC 8.7); needs the geotransformer matcher's patch grouping.
name: lgr
acceptance_radius: 0.1
correspondence_threshold: 3
num_refinement_steps: 5
correspondence_limit: null
