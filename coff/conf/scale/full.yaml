# The models' own (official) sizes: nothing to change.
