# No superpoint-level image fusion (stage 2 off).
name: none
