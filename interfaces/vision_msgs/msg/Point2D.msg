# A point in an image plane, in pixels (sub-pixel values allowed).
float64 x
float64 y
