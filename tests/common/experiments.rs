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

/// Every message of a Watch of `id` until the experiment is finished, within `limit`.
pub async fn watch_all(
    c: &mut ExperimentClient,
    id: &str,
    limit: std::time::Duration,
) -> Vec<pb::Experiment> {
    let mut s = c
        .watch(pb::WatchExperimentRequest {
            experiment_id: id.into(),
        })
        .await
        .unwrap()
        .into_inner();
    let mut seen = Vec::new();
    tokio::time::timeout(limit, async {
        while let Some(e) = s.message().await.unwrap() {
            seen.push(e);
        }
    })
    .await
    .unwrap_or_else(|_| panic!("{id} did not finish within {limit:?}"));
    seen
}

pub fn state(e: &pb::Experiment) -> pb::ExperimentState {
    pb::ExperimentState::try_from(e.state).unwrap()
}
