//! Store errors in the user's words: what went wrong with which URL (no credentials, rejected,
//! denied, no bucket or object, a timeout after retries), with the S3 error body cut to its
//! code and message, and no credential in the text.

/// Removes credentials from a message: the store's errors do not carry them, but a message
/// that ends up in a log or summary must be safe even if a future client's did.
pub(super) fn scrub(message: &str) -> String {
    let mut out = message.to_owned();
    for var in [
        "AWS_SECRET_ACCESS_KEY",
        "AWS_SESSION_TOKEN",
        "AWS_ACCESS_KEY_ID",
        "GOOGLE_SERVICE_ACCOUNT_KEY",
        "AZURE_STORAGE_ACCOUNT_KEY",
        "AZURE_STORAGE_SAS_KEY",
    ] {
        if let Ok(v) = std::env::var(var)
            && v.len() >= 4
        {
            out = out.replace(&v, "***");
        }
    }
    out
}

/// A store error as a message that says what went wrong with `url`, in the user's words.
pub(super) fn describe(url: &str, e: &object_store::Error) -> String {
    let detail = scrub(&shorten_xml(&error_chain(e)));
    let rejected = [
        "InvalidAccessKeyId",
        "SignatureDoesNotMatch",
        "InvalidClientTokenId",
        "ExpiredToken",
    ];
    let what = match e {
        _ if rejected.iter().any(|c| detail.contains(c)) => {
            format!("the credentials were rejected: {detail}")
        }
        _ if detail.contains("NoSuchBucket") => "no such bucket".to_owned(),
        object_store::Error::NotFound { .. } => "no such object".to_owned(),
        object_store::Error::Unauthenticated { .. } => {
            format!("the credentials were rejected: {detail}")
        }
        object_store::Error::PermissionDenied { .. } => {
            format!("access denied (check the bucket policy and the key's permissions): {detail}")
        }
        _ if detail.contains("AccessDenied") => {
            format!("access denied (check the bucket policy and the key's permissions): {detail}")
        }
        _ if detail.contains("timed out") || detail.contains("timeout") => {
            format!("the store did not answer in time, even after retries: {detail}")
        }
        _ => detail,
    };
    format!("{url}: {what}")
}

/// An S3 error body (`<?xml ...><Error><Code>AccessDenied</Code><Message>Access Denied</Message>
/// <RequestId>...`) as `AccessDenied: Access Denied`.
fn shorten_xml(text: &str) -> String {
    let Some(at) = text.find("<?xml") else {
        return text.to_owned();
    };
    let tag = |name: &str| {
        let open = format!("<{name}>");
        let start = text[at..].find(&open)? + at + open.len();
        let end = text[start..].find(&format!("</{name}>"))? + start;
        Some(text[start..end].to_owned())
    };
    match (tag("Code"), tag("Message")) {
        (Some(code), Some(message)) => format!("{}{code}: {message}", &text[..at]),
        (Some(code), None) => format!("{}{code}", &text[..at]),
        _ => text.to_owned(),
    }
}

pub(super) fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let s_text = s.to_string();
        if !text.contains(&s_text) {
            text.push_str(": ");
            text.push_str(&s_text);
        }
        source = s.source();
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_s3_error_body_is_cut_to_its_code_and_message() {
        let text = "403 Forbidden: <?xml version=\"1.0\"?><Error><Code>AccessDenied</Code>\
                    <Message>Access Denied</Message><RequestId>x</RequestId></Error>";
        assert_eq!(
            shorten_xml(text),
            "403 Forbidden: AccessDenied: Access Denied"
        );
        assert_eq!(shorten_xml("no body"), "no body");
    }

    #[test]
    fn messages_name_the_case() {
        let e = |detail: &str| object_store::Error::Generic {
            store: "S3",
            source: detail.to_owned().into(),
        };
        let url = "s3://b/k";
        assert!(
            describe(url, &e("<Code>InvalidAccessKeyId</Code>"))
                .contains("credentials were rejected")
        );
        assert!(describe(url, &e("NoSuchBucket")).ends_with("s3://b/k: no such bucket"));
        assert!(describe(url, &e("operation timed out")).contains("did not answer in time"));
        let missing = object_store::Error::NotFound {
            path: "k".into(),
            source: "404".to_owned().into(),
        };
        assert_eq!(describe(url, &missing), "s3://b/k: no such object");
    }
}
