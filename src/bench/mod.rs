//! Every `vloc bench ...`: benchmarks that print their figures (library rooms hold no bench code).

pub mod refine;
