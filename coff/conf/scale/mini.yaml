# CPU-sized models: model_scale/mini_<model>.yaml resizes the chosen model (experiment/mini_common).
