//! `tribo-plant`: the plant simulator that stands in for the rig's hardware.
//!
//! A block of mass m on a spring of stiffness k rides a belt moving at v0; friction between
//! belt and block makes it stick and slip (method section 1). The library holds the
//! mechanics ([`dynamics`]), the true friction laws ([`friction`]: Coulomb, Stribeck,
//! LuGre), one simulated rig with belt profile and noisy sensors ([`sim`]), its config
//! ([`config`]), the process loops over iceoryx2 ([`run`]) and the figures the report and
//! the tests take from its ground truth ([`figures`]).
//!
//! ```
//! use tribo_plant::config::PlantConfig;
//! let cfg = PlantConfig::from_str("plant.toml".as_ref(), "[friction]\nmodel = \"coulomb\"").unwrap();
//! let mut sim = cfg.simulation();
//! let row = sim.advance(0.0, false);
//! assert_eq!(row.position_m, -0.02);
//! ```

#![forbid(unsafe_code)]

pub mod config;
pub mod dynamics;
pub mod figures;
pub mod friction;
pub mod run;
pub mod sim;
pub mod stability;
