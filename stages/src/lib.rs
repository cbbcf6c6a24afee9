//! # sagnac-stages
//!
//! Every built-in stage of sagnac: reading and writing recordings, the simulator, unit scaling,
//! block averaging, lost-row accounting, turntable delay estimation, polynomial detrending, the overlapping Allan
//! deviation, the 5-term Allan fit and comparisons of results. The numeric
//! work lives in [`kernels`] as plain slice functions; the stage modules adapt them to Arrow
//! tables and typed parameters.

pub mod columns;
pub mod estimation;
pub mod io;
pub mod kernels;
pub mod navigation;
pub mod noise;
pub mod report;
pub mod signal;
pub mod three_step;
pub mod turntable;
pub mod units;

use sagnac_engine::Registry;
use sagnac_engine::registry::DuplicateStage;

/// Registers every built-in stage.
pub fn register_all(registry: &mut Registry) -> Result<(), DuplicateStage> {
    registry.register(io::read::factory())?;
    registry.register(io::read_table::factory())?;
    registry.register(io::write::factory())?;
    registry.register(io::simulate::factory())?;
    registry.register(signal::scale::factory())?;
    registry.register(signal::average::factory())?;
    registry.register(signal::revolution::factory())?;
    registry.register(signal::spectrum::factory())?;
    registry.register(signal::harmonic_fit::factory())?;
    registry.register(signal::sync::factory())?;
    registry.register(signal::detrend::factory())?;
    registry.register(signal::gaps::factory())?;
    registry.register(turntable::scale_factor::factory())?;
    registry.register(turntable::compensate::factory())?;
    registry.register(navigation::strapdown::factory())?;
    registry.register(navigation::coarse_align::factory())?;
    registry.register(navigation::fine_align::factory())?;
    registry.register(navigation::errors::factory())?;
    registry.register(navigation::alignment_fit::factory())?;
    registry.register(estimation::rls::factory())?;
    registry.register(estimation::spread::factory())?;
    registry.register(three_step::velocity::factory(
        three_step::velocity::Step::One,
    ))?;
    registry.register(three_step::velocity::factory(
        three_step::velocity::Step::Three,
    ))?;
    registry.register(three_step::rate::factory(three_step::rate::RateStep::Two))?;
    registry.register(three_step::rate::factory(
        three_step::rate::RateStep::ThreeB,
    ))?;
    registry.register(three_step::update::factory())?;
    registry.register(noise::allan::factory())?;
    registry.register(noise::allan_fit::factory())?;
    registry.register(report::compare::factory())?;
    registry.register(report::plot::factory())?;
    registry.register(report::unpivot::factory())?;
    Ok(())
}

/// A registry with every built-in stage.
pub fn builtin_registry() -> Registry {
    let mut r = Registry::new();
    register_all(&mut r).expect("built-in stage names are unique");
    r
}
