"""ros: the predictor node, its parameters, message conversions and bag replay over DDS."""
