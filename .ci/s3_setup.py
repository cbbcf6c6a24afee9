"""Prepares two local S3-compatible test servers (moto) for the object-store tests.

OPEN accepts any credentials: the bucket the functional tests use. AUTH checks them (moto's
INITIAL_NO_AUTH_ACTION_COUNT=6): its first six, unauthenticated, actions create a user with
full S3 access and a read-only one, for the rejected-credentials and access-denied cases.
(moto rejects the signature of a listing with a prefix when it checks credentials, so the
functional tests cannot run there.) Prints the settings the tests read as `export` lines.

Usage: python3 .ci/s3_setup.py http://127.0.0.1:OPEN_PORT http://127.0.0.1:AUTH_PORT
"""

import json
import sys

import boto3

OPEN, ENDPOINT = sys.argv[1], sys.argv[2]
BUCKET = "sagnac-ci"
open_s3 = boto3.client(
    "s3",
    endpoint_url=OPEN,
    region_name="us-east-1",
    aws_access_key_id="sagnac-test",
    aws_secret_access_key="sagnac-test-secret",
)
open_s3.create_bucket(Bucket=BUCKET)
boot = dict(
    endpoint_url=ENDPOINT,
    region_name="us-east-1",
    aws_access_key_id="bootstrap",
    aws_secret_access_key="bootstrap",
)
iam = boto3.client("iam", **boot)


def user(name, actions):
    iam.create_user(UserName=name)
    iam.put_user_policy(
        UserName=name,
        PolicyName="s3",
        PolicyDocument=json.dumps(
            {
                "Version": "2012-10-17",
                "Statement": [{"Effect": "Allow", "Action": actions, "Resource": "*"}],
            }
        ),
    )
    return iam.create_access_key(UserName=name)["AccessKey"]


# Six actions: the server is started with INITIAL_NO_AUTH_ACTION_COUNT=6.
writer = user("sagnac-ci", ["s3:*"])
reader = user("sagnac-ci-reader", ["s3:GetObject", "s3:ListBucket"])
s3 = boto3.client(
    "s3",
    **dict(
        boot,
        aws_access_key_id=writer["AccessKeyId"],
        aws_secret_access_key=writer["SecretAccessKey"],
    ),
)
s3.create_bucket(Bucket=BUCKET)
print(f"export SAGNAC_TEST_S3_ENDPOINT={OPEN}")
print(f"export SAGNAC_TEST_S3_BUCKET={BUCKET}")
print("export SAGNAC_TEST_S3_KEY_ID=sagnac-test")
print("export SAGNAC_TEST_S3_SECRET=sagnac-test-secret")
print(f"export SAGNAC_TEST_S3_AUTH_ENDPOINT={ENDPOINT}")
print(f"export SAGNAC_TEST_S3_AUTH_KEY_ID={writer['AccessKeyId']}")
print(f"export SAGNAC_TEST_S3_AUTH_SECRET={writer['SecretAccessKey']}")
print(f"export SAGNAC_TEST_S3_READER_KEY_ID={reader['AccessKeyId']}")
print(f"export SAGNAC_TEST_S3_READER_SECRET={reader['SecretAccessKey']}")
