pub mod score;
pub mod simscan;
