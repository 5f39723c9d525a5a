//! Features of one interruption: the words (normalised as an ASR gives them) and the timing.
//! The acoustic front end and the model tokens join here in later stages.

pub mod acoustic;
pub mod audio;
pub mod lexical;
pub mod overlap;
pub mod summary;
pub mod text;
pub mod timing;
pub mod wide;
