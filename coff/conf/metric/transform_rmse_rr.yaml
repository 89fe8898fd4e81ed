# Per-pair RRE / RTE / RMSE against each pair's own GT (online evaluator, SPEC 11.6); RR for datasets without gt.log.
name: transform_rmse_rr
rmse_threshold: 0.2     # registered iff mean |T_gt^-1 T_est p - p| over src points < this
