/*
 * The Coulomb friction model as a tribo plugin written in C, against tribo_plugin.h alone:
 * F(v) = mu_coulomb * F_N * sgn(v), stateless, passive.
 *
 * Parameters (the TOML table tribod hands over; this plugin reads one key per line):
 *     mu_coulomb = 0.25
 *
 * Built with -DTRIBO_DEFECT_NULL_RESET or -DTRIBO_DEFECT_LONG_NAME it is one of the test
 * libraries a host must refuse: a descriptor with a NULL function, or a name that claims
 * 2^40 bytes.
 */
#include <ctype.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tribo_plugin.h"

typedef struct coulomb {
    double coulomb_n;
    char error[128];
} coulomb;

/* Copies `text` into the host's buffer (truncated to `cap`); its full length to `len`. */
static void put_text(const char *text, uint8_t *buf, size_t cap, size_t *len) {
    size_t n = strlen(text);
    if (buf != NULL && cap > 0) {
        memcpy(buf, text, n < cap ? n : cap);
    }
    if (len != NULL) {
        *len = n;
    }
}

/* Reads `mu_coulomb = X` lines; anything else is an error written to `err`. */
static int parse_params(const uint8_t *params, size_t len, double *mu, char *err,
                        size_t err_cap) {
    char line[256];
    size_t at = 0;
    while (at < len) {
        size_t end = at;
        while (end < len && params[end] != '\n') {
            end++;
        }
        size_t n = end - at;
        if (n >= sizeof line) {
            snprintf(err, err_cap, "a parameter line is longer than %zu bytes", sizeof line - 1);
            return -1;
        }
        memcpy(line, params + at, n);
        line[n] = '\0';
        at = end + 1;
        char *s = line;
        while (isspace((unsigned char)*s)) {
            s++;
        }
        if (*s == '\0' || *s == '#') {
            continue;
        }
        double value;
        char rest;
        if (sscanf(s, "mu_coulomb = %lf %c", &value, &rest) == 1) {
            if (!(value >= 0.0 && value <= 10.0)) {
                snprintf(err, err_cap, "mu_coulomb must be in [0, 10], got %g", value);
                return -1;
            }
            *mu = value;
        } else {
            snprintf(err, err_cap, "unknown or malformed parameter: %.64s", s);
            return -1;
        }
    }
    return 0;
}

static int32_t create(const uint8_t *params, size_t params_len,
                      const tribo_model_context *context, void **out_instance, uint8_t *err,
                      size_t err_cap, size_t *err_len) {
    char message[160] = "";
    if (context == NULL || out_instance == NULL) {
        put_text("null argument", err, err_cap, err_len);
        return TRIBO_STATUS_INVALID_ARGUMENT;
    }
    double mu = 0.25;
    if (parse_params(params, params_len, &mu, message, sizeof message) != 0) {
        put_text(message, err, err_cap, err_len);
        return TRIBO_STATUS_ERROR;
    }
    coulomb *model = calloc(1, sizeof *model);
    if (model == NULL) {
        put_text("out of memory", err, err_cap, err_len);
        return TRIBO_STATUS_ERROR;
    }
    model->coulomb_n = mu * context->normal_force_n;
    *out_instance = model;
    put_text("", err, err_cap, err_len);
    return TRIBO_STATUS_OK;
}

static void destroy(void *instance) { free(instance); }

static int32_t estimate(void *instance, const tribo_tick_input *input,
                        tribo_tick_output *output) {
    if (instance == NULL || input == NULL || output == NULL) {
        return TRIBO_STATUS_INVALID_ARGUMENT;
    }
    const coulomb *model = instance;
    double v = input->slip_velocity_m_per_s;
    double sign = v > 0.0 ? 1.0 : (v < 0.0 ? -1.0 : 0.0);
    output->friction_n = model->coulomb_n * sign;
    output->flags = 0;
    output->reserved = 0;
    return TRIBO_STATUS_OK;
}

#ifndef TRIBO_DEFECT_NULL_RESET
static int32_t reset(void *instance) {
    return instance == NULL ? TRIBO_STATUS_INVALID_ARGUMENT : TRIBO_STATUS_OK;
}
#endif

/* Stateless: the state is empty, and only empty state is accepted. */
static int32_t export_state(void *instance, uint8_t *buf, size_t cap, size_t *len) {
    (void)buf;
    (void)cap;
    if (instance == NULL || len == NULL) {
        return TRIBO_STATUS_INVALID_ARGUMENT;
    }
    *len = 0;
    return TRIBO_STATUS_OK;
}

static int32_t import_state(void *instance, const uint8_t *buf, size_t len) {
    (void)buf;
    if (instance == NULL) {
        return TRIBO_STATUS_INVALID_ARGUMENT;
    }
    if (len != 0) {
        coulomb *model = instance;
        snprintf(model->error, sizeof model->error,
                 "a stateless model imports no state, got %zu bytes", len);
        return TRIBO_STATUS_ERROR;
    }
    return TRIBO_STATUS_OK;
}

static size_t last_error(void *instance, uint8_t *buf, size_t cap) {
    size_t len = 0;
    put_text(instance == NULL ? "null instance" : ((coulomb *)instance)->error, buf, cap,
             &len);
    return len;
}

static size_t diagnostics(void *instance, double *out, size_t cap) {
    (void)instance;
    (void)out;
    (void)cap;
    return 0;
}

#ifdef TRIBO_DEFECT_LONG_NAME
#define NAME {(const uint8_t *)"c-coulomb", (size_t)1 << 40}
#else
#define NAME TRIBO_STR("c-coulomb")
#endif

#ifdef TRIBO_DEFECT_NULL_RESET
#define RESET NULL
#else
#define RESET reset
#endif

static const tribo_plugin_descriptor DESCRIPTOR = {
    .abi_version = TRIBO_ABI_VERSION,
    .descriptor_size = sizeof(tribo_plugin_descriptor),
    .context_size = sizeof(tribo_model_context),
    .input_size = sizeof(tribo_tick_input),
    .output_size = sizeof(tribo_tick_output),
    .flags = TRIBO_MODEL_PASSIVE,
    .name = NAME,
    .version = TRIBO_STR("0.1.0"),
    .state_format = TRIBO_STR("stateless/1"),
    .create = create,
    .destroy = destroy,
    .estimate = estimate,
    .reset = RESET,
    .export_state = export_state,
    .import_state = import_state,
    .last_error = last_error,
    .diagnostics = diagnostics,
};

const tribo_plugin_descriptor *tribo_plugin_entry(void) { return &DESCRIPTOR; }
