//! ExperimentService calls the experiment tests share (each unwraps: a failed call fails the
//! test where it happened).
#![allow(dead_code)] // not every test binary that includes `common` uses each helper

use torqued::client::ExperimentClient;
use torqued::wire::proto::v1 as pb;

pub async fn submit(c: &mut ExperimentClient, spec: pb::ExperimentSpec) -> pb::Experiment {
    c.submit(pb::SubmitExperimentRequest { spec: Some(spec) })
        .await
        .unwrap()
        .into_inner()
}

pub async fn get(c: &mut ExperimentClient, id: &str) -> pb::Experiment {
    c.get(pb::GetExperimentRequest {
        experiment_id: id.into(),
    })
    .await
    .unwrap()
    .into_inner()
}

pub fn state(e: &pb::Experiment) -> pb::ExperimentState {
    pb::ExperimentState::try_from(e.state).unwrap()
}
