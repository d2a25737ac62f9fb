//! The shipped recognizers, embedded in the binary (`models/recognizer/`, trained on the
//! default SYNTHETIC set; `models/README.md` says how): `recognizer_all` for the live node,
//! and one per LOSO fold for the harness. The live node uses the first unless its
//! configuration names another model, so the README's one command runs activity-aware with
//! no file to fetch; `eval recognition` scores the fold models when the data set is the one
//! they were trained on ([`trained_on`]), and trains otherwise. The predictor's fold models
//! (`models/predictor/`, with and without MP labels) give `eval`'s `transformer` and
//! `transformer_no_mp` rows on that data set the same way, and `predictor_all` /
//! `predictor_no_mp_all` are the live node's `transformer` and `transformer_no_mp`.

use std::path::Path;

use teleop_data::dataset::{Dataset, Manifest};

use crate::predictor::{Predictor, PredictorHeader};
use crate::recognizer::{ModelHeader, Recognizer};
use crate::Result;

macro_rules! shipped {
    ($name:literal) => {
        shipped!("recognizer", $name)
    };
    ($dir:literal, $name:expr) => {
        (
            concat!("models/", $dir, "/", $name, " (embedded)"),
            include_str!(concat!("../../../models/", $dir, "/", $name, ".json")),
            include_bytes!(concat!("../../../models/", $dir, "/", $name, ".safetensors")).as_slice(),
        )
    };
}

/// The six LOSO fold models `<prefix>_T01` … `<prefix>_T06` of `models/<dir>/`.
macro_rules! shipped_folds {
    ($dir:literal, $prefix:literal) => {
        [
            shipped!($dir, concat!($prefix, "_T01")),
            shipped!($dir, concat!($prefix, "_T02")),
            shipped!($dir, concat!($prefix, "_T03")),
            shipped!($dir, concat!($prefix, "_T04")),
            shipped!($dir, concat!($prefix, "_T05")),
            shipped!($dir, concat!($prefix, "_T06")),
        ]
    };
}

/// One embedded model: how it is named, its header text, its weights.
type Embedded = (&'static str, &'static str, &'static [u8]);

/// The live recognizer (trained on every trial number).
const LIVE: Embedded = shipped!("recognizer_all");
/// The fold models, by held-out trial number 1…6.
const FOLDS: [Embedded; 6] = shipped_folds!("recognizer", "recognizer");

/// The predictor's fold models (`models/predictor/`), by held-out trial number: with MP
/// labels (`predictor_T0k`, `eval`'s `transformer` rows) and without (`predictor_no_mp_T0k`,
/// `transformer_no_mp`).
const PREDICTOR_FOLDS: [Embedded; 6] = shipped_folds!("predictor", "predictor");
const PREDICTOR_NO_MP_FOLDS: [Embedded; 6] = shipped_folds!("predictor", "predictor_no_mp");

/// The live node's predictors (trained on every trial number), by model prefix.
const PREDICTOR_LIVE: [(&str, Embedded); 2] = [
    ("predictor", shipped!("predictor", "predictor_all")),
    ("predictor_no_mp", shipped!("predictor", "predictor_no_mp_all")),
];

/// How errors and logs name the live recognizer.
pub const LIVE_RECOGNIZER_NAME: &str = LIVE.0;

fn load((name, header, weights): Embedded) -> Result<(Recognizer, ModelHeader)> {
    Recognizer::from_bytes(header, weights, Path::new(name), Path::new(name))
}

/// The shipped live recognizer.
pub fn live_recognizer() -> Result<(Recognizer, ModelHeader)> {
    load(LIVE)
}

/// The shipped model of the fold that holds out trial number `held_out`, if there is one.
pub fn fold_recognizer(held_out: u32) -> Option<Result<(Recognizer, ModelHeader)>> {
    let i = usize::try_from(held_out).ok()?.checked_sub(1)?;
    FOLDS.get(i).map(|e| load(*e))
}

/// The shipped predictor whose files start with `model_prefix` (the registry's
/// `HorizonInput::model_prefix`: `predictor` or `predictor_no_mp`) of the fold that holds out
/// trial number `held_out`; `None` for another prefix or fold.
pub fn fold_predictor(model_prefix: &str, held_out: u32) -> Option<Result<(Predictor, PredictorHeader)>> {
    let folds = match model_prefix {
        "predictor" => &PREDICTOR_FOLDS,
        "predictor_no_mp" => &PREDICTOR_NO_MP_FOLDS,
        _ => return None,
    };
    let i = usize::try_from(held_out).ok()?.checked_sub(1)?;
    folds.get(i).map(|(name, header, weights)| Predictor::from_bytes(header, weights, Path::new(name), Path::new(name)))
}

/// The shipped live predictor (`<model_prefix>_all`) and how it is named; `None` for a
/// prefix with none.
pub fn live_predictor(model_prefix: &str) -> Option<(&'static str, Result<(Predictor, PredictorHeader)>)> {
    let (_, (name, header, weights)) = PREDICTOR_LIVE.iter().find(|(p, _)| *p == model_prefix)?;
    Some((name, Predictor::from_bytes(header, weights, Path::new(name), Path::new(name))))
}

/// Whether a model's header says it was trained on `ds` as loaded: the same manifest
/// (generator, seed, skills, synthetic; `frame` is not compared, older headers lack it) and
/// the same number of trials. A data set without a manifest never matches.
pub fn trained_on(header: &ModelHeader, ds: &Dataset) -> bool {
    training_matches(&header.training, ds)
}

/// [`trained_on`] for any model's `training` record.
pub fn training_matches(training: &serde_json::Value, ds: &Dataset) -> bool {
    let data = &training["data_set"];
    let Ok(m) = serde_json::from_value::<Manifest>(data["manifest"].clone()) else { return false };
    data["trials"].as_u64().is_some_and(|n| ds.generated_as(&m, n as usize))
}
