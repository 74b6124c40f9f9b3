image: map.pgm
resolution: 1
origin: [-8.84375, -57.84375, 0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
mode: trinary
