//! gaitd, the real-time Go1 control daemon: the safety state machine with the stand
//! controller ([`controller`]), the learned controllers ([`learned`]) and the tick that joins
//! them ([`tick::Gaitd`]), run by the controller host (`gaitd-host`) on a 330 Hz
//! absolute-deadline timer or once per state in lockstep.

pub mod config;
pub mod controller;
pub mod learned;
pub mod tick;
