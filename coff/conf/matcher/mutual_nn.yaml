# Nearest neighbours in descriptor space (classical baseline).
name: mutual_nn
mutual: true
