"""Image processing and multi-view geometry shared by the tracker and the mapper.

`pyramid` builds the 4-level image pyramid with FAST corners per level;
`patch` extracts and warps 8x8 patches, scores them by zero-mean SSD and
refines a match to sub-pixel accuracy. Both are pure numpy/OpenCV functions
with no state, vectorised over many points at once so the per-frame tracker
stays within its time budget. `twoview` finds the relative pose of two views
and triangulates them (the map's initialisation and the tracker's init gate);
`ba` is the bundle adjuster both use. Nothing here knows a stage.
"""
