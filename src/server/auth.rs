//! Bearer-token authentication: who is calling.
//!
//! Every ControlService call carries `authorization: Bearer <token>`; the token names a
//! *principal*, and a session belongs to the principal that created it. Tokens are compared in
//! constant time (each candidate is compared in full, and every configured token is tried), so
//! the time a refusal takes says nothing about how close a guess was.
//!
//! Without configured tokens (the loopback quickstart) every caller is [`Principal::anonymous`].
//!
//! ```
//! use torqued::server::auth::{Tokens, Principal};
//! let tokens = Tokens::new(vec![("lab-a".into(), "s3cret-token-of-lab-a".into())]).unwrap();
//! let who = tokens.authenticate(Some("Bearer s3cret-token-of-lab-a")).unwrap();
//! assert_eq!(who, Principal::from("lab-a"));
//! assert_eq!(
//!     tokens.authenticate(Some("Bearer guess")).unwrap_err().code(),
//!     tonic::Code::Unauthenticated
//! );
//! ```

use std::sync::Arc;

use tonic::{Request, Status};

/// Who a call comes from; sessions are bound to it.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Principal(Arc<str>);

impl Principal {
    /// The caller when the server has no tokens configured.
    pub fn anonymous() -> Self {
        Self::from("anonymous")
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl From<&str> for Principal {
    fn from(s: &str) -> Self {
        Self(Arc::from(s))
    }
}

impl std::fmt::Display for Principal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// A token list that cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TokenError {
    #[error("tokens[{index}].token: shorter than {MIN_TOKEN_LEN} characters")]
    TooShort { index: usize },
    #[error("tokens[{index}].token: only printable ASCII without spaces can be sent in a header")]
    NotHeaderSafe { index: usize },
    #[error("tokens[{index}].principal: empty")]
    EmptyPrincipal { index: usize },
    #[error("tokens[{index}].token: the same token as tokens[{first}]")]
    Duplicate { index: usize, first: usize },
}

/// Shortest token accepted: 16 characters (with random hex, 64 bits).
pub const MIN_TOKEN_LEN: usize = 16;

/// The configured tokens and their principals.
#[derive(Clone)]
pub struct Tokens {
    entries: Vec<(Box<[u8]>, Principal)>,
}

impl std::fmt::Debug for Tokens {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print a token.
        f.debug_struct("Tokens")
            .field(
                "principals",
                &self.entries.iter().map(|e| &e.1).collect::<Vec<_>>(),
            )
            .finish()
    }
}

impl Tokens {
    /// `(principal, token)` pairs; several tokens may name one principal.
    pub fn new(pairs: Vec<(String, String)>) -> Result<Self, TokenError> {
        let mut entries: Vec<(Box<[u8]>, Principal)> = Vec::with_capacity(pairs.len());
        for (index, (principal, token)) in pairs.into_iter().enumerate() {
            if principal.trim().is_empty() {
                return Err(TokenError::EmptyPrincipal { index });
            }
            if token.len() < MIN_TOKEN_LEN {
                return Err(TokenError::TooShort { index });
            }
            if !token.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(TokenError::NotHeaderSafe { index });
            }
            if let Some(first) = entries.iter().position(|e| &*e.0 == token.as_bytes()) {
                return Err(TokenError::Duplicate { index, first });
            }
            entries.push((
                token.into_bytes().into(),
                Principal::from(principal.as_str()),
            ));
        }
        Ok(Self { entries })
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Whether some token names this principal.
    pub fn has_principal(&self, principal: &str) -> bool {
        self.entries.iter().any(|e| e.1.as_str() == principal)
    }

    /// The principal of an `authorization` header value; UNAUTHENTICATED otherwise.
    pub fn authenticate(&self, header: Option<&str>) -> Result<Principal, Status> {
        let header = header.ok_or_else(|| {
            Status::unauthenticated("authorization: missing; send 'authorization: Bearer <token>'")
        })?;
        let token = header
            .strip_prefix("Bearer ")
            .or_else(|| header.strip_prefix("bearer "))
            .ok_or_else(|| {
                Status::unauthenticated("authorization: not of the form 'Bearer <token>'")
            })?;
        self.principal(token)
            .ok_or_else(|| Status::unauthenticated("authorization: unknown token"))
    }

    /// The principal a bare token names, if any (compared in constant time with every entry).
    pub fn principal(&self, token: &str) -> Option<Principal> {
        let mut found: Option<&Principal> = None;
        for (known, principal) in &self.entries {
            // Every entry is compared, whatever matched before.
            if crate::http::constant_time_eq(known, token.as_bytes()) {
                found = Some(principal);
            }
        }
        found.cloned()
    }
}

/// The tonic interceptor: puts the caller's [`Principal`] into the request's extensions.
#[derive(Clone)]
pub struct Authenticator {
    tokens: Option<Arc<Tokens>>,
}

impl Authenticator {
    /// `None`: no authentication, every caller is [`Principal::anonymous`].
    pub fn new(tokens: Option<Arc<Tokens>>) -> Self {
        Self { tokens }
    }
}

impl tonic::service::Interceptor for Authenticator {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        let principal = match &self.tokens {
            None => Principal::anonymous(),
            Some(tokens) => {
                let header = request
                    .metadata()
                    .get("authorization")
                    .and_then(|v| v.to_str().ok());
                // Counted with every other error by `server::errors`.
                tokens.authenticate(header).inspect_err(|e| {
                    tracing::debug!(reason = e.message(), "refused a call");
                })?
            }
        };
        request.extensions_mut().insert(principal);
        Ok(request)
    }
}

/// The principal the interceptor attached to a request.
pub fn principal_of<T>(request: &Request<T>) -> Result<Principal, Status> {
    request
        .extensions()
        .get::<Principal>()
        .cloned()
        .ok_or_else(|| {
            Status::internal("no principal: the service was built without its interceptor")
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tokens() -> Tokens {
        Tokens::new(vec![
            ("lab-a".into(), "aaaaaaaaaaaaaaaa-1".into()),
            ("lab-b".into(), "bbbbbbbbbbbbbbbb-2".into()),
            ("lab-a".into(), "aaaaaaaaaaaaaaaa-3".into()),
        ])
        .unwrap()
    }

    #[test]
    fn each_token_names_its_principal() {
        let t = tokens();
        assert_eq!(
            t.authenticate(Some("Bearer aaaaaaaaaaaaaaaa-1"))
                .unwrap()
                .as_str(),
            "lab-a"
        );
        assert_eq!(
            t.authenticate(Some("Bearer bbbbbbbbbbbbbbbb-2"))
                .unwrap()
                .as_str(),
            "lab-b"
        );
        assert_eq!(
            t.authenticate(Some("Bearer aaaaaaaaaaaaaaaa-3"))
                .unwrap()
                .as_str(),
            "lab-a"
        );
    }

    #[test]
    fn prefixes_extensions_and_other_schemes_are_refused() {
        let t = tokens();
        for bad in [
            None,
            Some(""),
            Some("aaaaaaaaaaaaaaaa-1"),
            Some("Basic aaaaaaaaaaaaaaaa-1"),
            Some("Bearer aaaaaaaaaaaaaaaa-"),
            Some("Bearer aaaaaaaaaaaaaaaa-11"),
            Some("Bearer "),
        ] {
            let e = t.authenticate(bad).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{bad:?}");
        }
    }

    #[test]
    fn constant_time_eq_agrees_with_eq() {
        let words: [&[u8]; 6] = [b"", b"a", b"ab", b"abc", b"abd", b"b"];
        for a in words {
            for b in words {
                assert_eq!(crate::http::constant_time_eq(a, b), a == b, "{a:?} {b:?}");
            }
        }
    }

    #[test]
    fn weak_or_duplicate_tokens_are_refused_by_index() {
        assert_eq!(
            Tokens::new(vec![("a".into(), "short".into())]).unwrap_err(),
            TokenError::TooShort { index: 0 }
        );
        assert_eq!(
            Tokens::new(vec![("a".into(), "with a space in it!".into())]).unwrap_err(),
            TokenError::NotHeaderSafe { index: 0 }
        );
        assert_eq!(
            Tokens::new(vec![
                ("a".into(), "0123456789abcdef".into()),
                ("b".into(), "0123456789abcdef".into())
            ])
            .unwrap_err(),
            TokenError::Duplicate { index: 1, first: 0 }
        );
        assert_eq!(
            Tokens::new(vec![(" ".into(), "0123456789abcdef".into())]).unwrap_err(),
            TokenError::EmptyPrincipal { index: 0 }
        );
    }

    #[test]
    fn debug_never_shows_a_token() {
        let s = format!("{:?}", tokens());
        assert!(!s.contains("aaaa") && s.contains("lab-a"), "{s}");
    }
}
