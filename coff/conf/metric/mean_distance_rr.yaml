# IndoorLRS / ScanNet++ registration recall (SPEC 12.3): mean point distance over the first id's fragment.
name: mean_distance_rr
benchmark_dir: null     # folder of <scene>/gt.log; null: the dataset's metadata/benchmarks/<benchmark>
rmse_threshold: 0.2     # registered iff mean distance <= this (inclusive)
ref_first: null         # gt.log block "i j" has the ref first (IndoorLRS) or the src (ScanNet++); null: the dataset's
