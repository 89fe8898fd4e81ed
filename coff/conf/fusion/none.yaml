# Geometry only.
name: none
