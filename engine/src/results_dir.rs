//! Where a run's results go: a local directory (staged beside it and renamed into place) or
//! an object-store prefix (staged in a local temporary directory, then published with
//! [`crate::store::publish`]). Runs write into [`ResultsDir::path`] either way.

use std::path::{Path, PathBuf};

use crate::exec::RunOutput;
use crate::output::{StagingDir, TempDir};
use crate::store::{ObjectUrl, check_target, publish, remote_url};

/// A results directory being written.
#[derive(Debug)]
pub struct ResultsDir {
    staging: StagingDir,
    remote: Option<Remote>,
}

#[derive(Debug)]
struct Remote {
    url: ObjectUrl,
    /// The local temporary directory holding the staging directory, removed with it.
    _root: TempDir,
}

impl ResultsDir {
    /// Starts writing results for `out`. An object-store `out` is checked first (credentials,
    /// bucket, not someone else's prefix), so a run that could not store its results fails
    /// before it reads a byte.
    pub fn create(out: &Path) -> Result<Self, String> {
        match remote_url(out) {
            None => Ok(Self {
                staging: StagingDir::create(out)?,
                remote: None,
            }),
            Some(url) => {
                let url = url?;
                check_target(&url)?;
                let root = TempDir::new("sagnac-results-");
                let staging = StagingDir::create(&root.path().join("out"))?;
                Ok(Self {
                    staging,
                    remote: Some(Remote { url, _root: root }),
                })
            }
        }
    }

    /// The local directory the run writes into.
    pub fn path(&self) -> &Path {
        &self.staging.path
    }

    /// Moves the files the runs' stages staged (plots) into place, then commits: the end of
    /// every run.
    pub fn commit_with<'a>(
        self,
        outputs: impl IntoIterator<Item = &'a mut RunOutput>,
    ) -> Result<PathBuf, String> {
        for o in outputs {
            o.commit_files().map_err(|e| e.to_string())?;
        }
        self.commit()
    }

    /// Puts the results in place: renamed locally, or published to the store (the local
    /// temporary copy removed). Returns where they are, as given.
    pub fn commit(self) -> Result<PathBuf, String> {
        let Self { staging, remote } = self;
        match remote {
            None => staging.commit(),
            // The temporary copy goes when `remote` is dropped, whatever the outcome.
            Some(remote) => staging
                .commit()
                .and_then(|local| publish(&local, &remote.url))
                .map(|()| PathBuf::from(remote.url.to_string())),
        }
    }
}
