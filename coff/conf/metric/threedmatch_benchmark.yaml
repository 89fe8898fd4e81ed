# 3DMatch / 3DLoMatch (+ planar) registration recall (SPEC 12.2): info-matrix error on pairs with j > i + 1.
name: threedmatch_benchmark
benchmark_dir: null     # folder of <scene>/gt.log + gt.info; null: the dataset's metadata/benchmarks/<benchmark>
rmse_threshold: 0.2     # registered iff e < rmse_threshold^2 (strict)
orthonormalize_gt: false  # true: nearest rotation of each gt.log pose first (7-Scenes poses are not orthonormal)
