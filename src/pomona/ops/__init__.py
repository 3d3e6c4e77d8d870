"""Pure array/tensor functions with no I/O: masks <-> boxes/RLE, geometry, Matrix NMS."""
